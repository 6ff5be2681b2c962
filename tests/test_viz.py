"""`joint-calib viz`: the recording a log, a dataset and predictions turn into, read back from the
.rrd.

The small logs here are written with the real LogWriter (real MCAP) from a known joint motion, so
each test knows exactly how many rows every entity must hold and what the values must be.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import rerun.chunk as rrc
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from joint_calib.collect.log_format import (
    SENSOR_FROZEN,
    SENSOR_MISSING,
    SENSOR_RESET,
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_RELATIVE,
    TOPIC_TRACKER_STATE,
    TRACKING_RUNNING_OK,
    TRACKING_RUNNING_OUT_OF_RANGE,
    LogWriter,
    MagneticBatch,
    SimTruthBatch,
    TargetBatch,
    TrackerBatch,
    read_log,
)
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_quat
from joint_calib.viz.columns import state_changes
from joint_calib.viz.log_view import (
    VIEWED_TOPICS,
    Mounting,
    sensor_status_labels,
    tracker_state_labels,
)
from tests.helpers import RECORDINGS, REPO, CliResult, cli, run_cli, start_cli

RERUN = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
T0 = 1_760_000_000_000_000_000
MOUNT_X = Rotation.from_euler("xyz", [20, -35, 110], degrees=True)
MOUNT_Y = Rotation.from_euler("xyz", [-60, 15, 40], degrees=True)


def joint_angles(t_s: np.ndarray) -> np.ndarray:
    """A smooth motion inside the default rig's limits (rad)."""
    return np.stack(
        [
            -0.4 + 0.3 * np.sin(0.9 * t_s),
            -0.7 + 0.3 * np.sin(0.6 * t_s + 1),
            -0.9 + 0.5 * np.sin(0.4 * t_s),
        ],
        axis=1,
    )


def write_log(
    path: Path, duration_s: float = 4.0, *, faults: bool = True, with_truth: bool = True
) -> dict:
    """A short log of the default rig with known faults; returns what went into it."""
    rig = load_rig()
    n = int(duration_s * 65)
    t_mag = T0 + (np.arange(n) * (1e9 / 65)).astype(np.int64)
    q_mag = joint_angles((t_mag - T0) / 1e9)
    s = 4
    field = (
        20 * np.sin(q_mag[:, None, :] * np.arange(1, s + 1)[None, :, None] + np.arange(3))
    ).astype(np.float32)
    status = np.zeros((n, s), np.uint32)
    if faults:
        status[10:14, 1] = SENSOR_FROZEN
        status[40, 2] = SENSOR_MISSING | SENSOR_RESET
        field[40, 2] = np.nan
        status[100:103, 0] = SENSOR_MISSING
        field[100:103, 0] = np.nan
    injected = np.zeros((n, s), np.uint32)
    if faults:
        injected[10:14, 1] = 2  # INJECT_FROZEN
        injected[70, 3] = 1  # INJECT_SPIKE (not flagged by status: the viewer shows it anyway)
    quat_mag = euler_to_quat(q_mag)

    m = int(duration_s * 90)
    t_trk = T0 + 5_000_000 + (np.arange(m) * (1e9 / 90)).astype(np.int64)
    q_trk = joint_angles((t_trk - T0) / 1e9)
    base = Rotation.from_euler("xyz", [0, 5, 10], degrees=True)
    base_q = np.tile(base.as_quat(), (m, 1))
    moving = base * MOUNT_X * Rotation.from_euler("xyz", q_trk) * MOUNT_Y
    pos = np.zeros((m, 2, 3))
    pos[:, 0] = [0.0, 1.2, 0.0]
    pos[:, 1] = [0.1, 1.0, 0.2]
    pose_valid = np.ones((m, 2), bool)
    result = np.full((m, 2), TRACKING_RUNNING_OK, np.int32)
    connected = np.ones((m, 2), bool)
    if faults:
        pose_valid[50:60, 1] = False
        result[50:60, 1] = TRACKING_RUNNING_OUT_OF_RANGE
        connected[200:205, 0] = False
        pose_valid[200:205, 0] = False

    k = int(duration_s * 50)
    t_tgt = T0 + (np.arange(k) * 2e7).astype(np.int64)
    q_tgt = joint_angles((t_tgt - T0) / 1e9 + 0.1)

    with LogWriter(
        path,
        sensor_ids=rig.magnetic.sensor_ids,
        tracker_serials=(rig.trackers.base_serial, rig.trackers.moving_serial),
    ) as w:
        w.add_metadata(
            "rig",
            {"json": json.dumps(rig.to_dict()), "joint": rig.joint.name, "euler": rig.joint.euler},
        )
        w.add_metadata("session", {"seed": "0", "speed": "max", "joint": rig.joint.name})
        if with_truth:
            w.add_metadata(
                "sim_truth",
                {
                    "json": json.dumps(
                        {
                            "mount_base_quat": MOUNT_X.as_quat().tolist(),
                            "mount_moving_quat": MOUNT_Y.as_quat().tolist(),
                        }
                    )
                },
            )
        w.write_event(T0, "session started")
        w.write_targets(TargetBatch(t_tgt, t_tgt, q_tgt))
        truth = SimTruthBatch(
            t_mag,
            t_mag,
            t_mag,
            q_mag,
            quat_mag,
            injected,
            field.astype(np.float32),
            np.full((n, s), 25.0, np.float32),
        )
        w.write_magnetic(MagneticBatch(t_mag, t_mag, field, status, truth=truth))
        if with_truth:
            w.write_sim_truth(truth)
        w.write_trackers(
            TrackerBatch(
                t_trk,
                t_trk,
                pos,
                np.stack([base_q, moving.as_quat()], axis=1),
                pose_valid,
                connected,
                result,
            )
        )
        w.write_event(T0 + int(duration_s * 1e9), "session ended", level="WARNING")
    return {
        "n_mag": n,
        "n_trk": m,
        "n_tgt": k,
        "field": field,
        "status": status,
        "q_mag": q_mag,
        "q_trk": q_trk,
        "injected": injected,
        "pose_valid": pose_valid,
        "connected": connected,
        "result": result,
    }


def read_rrd(path: Path) -> tuple[dict[str, int], dict[str, list], dict[str, set[str]]]:
    """Rows per entity (time-varying chunks), the values of each time-varying component, and
    the components logged statically per entity."""
    rows: dict[str, int] = defaultdict(int)
    values: dict[str, list] = defaultdict(list)
    static: dict[str, set[str]] = defaultdict(set)
    for chunk in rrc.RrdReader(path).stream():
        batch = chunk.to_record_batch()
        comps = [f.name for f in batch.schema if (f.metadata or {}).get(b"rerun:kind") == b"data"]
        if chunk.is_static:
            static[chunk.entity_path].update(comps)
            continue
        rows[chunk.entity_path] += chunk.num_rows
        for c in comps:
            values[f"{chunk.entity_path}:{c}"].extend(batch.column(c).to_pylist())
        if "log_time" in chunk.timeline_names:
            values[f"{chunk.entity_path}:log_time"].extend(
                batch.column("log_time").cast("int64").to_pylist()
            )
        if "frame" in chunk.timeline_names:
            values[f"{chunk.entity_path}:frame"].extend(batch.column("frame").to_pylist())
    return dict(rows), dict(values), dict(static)


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp("viz") / "sim.mcap"
    return path, write_log(path)


@pytest.fixture(scope="module")
def sim_rrd(sim_log: tuple[Path, dict]) -> tuple[Path, subprocess.CompletedProcess]:
    log_path, _ = sim_log
    out = log_path.with_name("sim.rrd")
    return out, run_cli("viz", str(log_path), "--save", str(out), timeout=120, cwd=REPO)


def test_log_to_rrd_verifies_and_holds_one_row_per_message(sim_log, sim_rrd):
    log_path, made = sim_log
    out, proc = sim_rrd
    assert proc.returncode == 0, proc.stderr
    assert "rerun " + str(out) in proc.stdout  # says how to open it
    verify = subprocess.run(
        [RERUN, "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60
    )
    assert verify.returncode == 0, verify.stderr + verify.stdout

    log = read_log(log_path)
    rows, values, static = read_rrd(out)
    n_mag, n_trk = len(log.stream(TOPIC_MAGNETIC)), len(log.stream(TOPIC_TRACKER_STATE))
    assert (n_mag, n_trk) == (made["n_mag"], made["n_trk"])
    for k in range(4):
        assert rows[f"/magnetic/s{k}/field"] == n_mag
    for i in range(3):
        assert rows[f"/angles/q{i}/target"] == len(log.stream(TOPIC_TARGET))
        assert rows[f"/angles/q{i}/truth"] == len(log.stream(TOPIC_SIM_TRUTH))
        assert rows[f"/angles/q{i}/trackers"] == len(log.stream(TOPIC_TRACKER_RELATIVE))
    assert rows["/joint/ball"] == len(log.stream(TOPIC_SIM_TRUTH))
    assert rows["/joint/socket/field"] == n_mag
    assert rows["/world/tracker_base"] == len(log.stream(TOPIC_TRACKER_BASE)) == n_trk
    assert rows["/world/tracker_moving"] == n_trk
    assert rows["/world/tracker_base/relative"] == n_trk
    assert rows["/events"] == 2
    # the ball's geometry and the session document are static
    assert {"Ellipsoids3D:half_sizes", "Ellipsoids3D:labels"} <= static["/joint/ball/sphere"]
    assert "Boxes3D:centers" in static["/joint/ball/magnets"]
    assert "TextDocument:text" in static["/metadata/session"]
    assert "/joint/ball_predicted" not in rows  # no predictions given


def test_field_values_and_fault_markers_match_the_log(sim_log, sim_rrd):
    _, made = sim_log
    out, _ = sim_rrd
    rows, values, _ = read_rrd(out)
    field, status = made["field"].astype(np.float64), made["status"]
    for k in range(4):
        got = np.array(values[f"/magnetic/s{k}/field:Scalars:scalars"], dtype=float)
        assert got.shape == (made["n_mag"], 4)  # x, y, z, |B|
        np.testing.assert_allclose(got[:, :3], field[:, k, :], rtol=1e-6, equal_nan=True)
        np.testing.assert_allclose(
            got[:, 3], np.linalg.norm(field[:, k, :], axis=1), rtol=1e-6, equal_nan=True
        )
        n_bad = int(np.count_nonzero(status[:, k]))
        assert rows.get(f"/magnetic/s{k}/faults", 0) == n_bad
        # the state lane sends a row only where the status changes
        assert rows[f"/state/sensor_s{k}"] == state_changes(sensor_status_labels(status[:, k]))
    lanes = [s[0] for s in values["/state/sensor_s1:StateChange:state"]]
    assert lanes == ["ok", "frozen", "ok"]
    lanes = [s[0] for s in values["/state/sensor_s2:StateChange:state"]]
    assert lanes == ["ok", "missing+reset", "ok"]
    # injected faults are marked even where the status bits missed them (s3's spike)
    assert rows["/magnetic/s3/injected"] == 1 and rows["/magnetic/s1/injected"] == 4
    # times are the log's own clock, frames the magnetic sample number
    t = np.array(values["/magnetic/s0/field:log_time"], dtype=np.int64)
    assert t[0] == T0 and np.all(np.diff(t) > 0)
    assert values["/magnetic/s0/field:frame"] == list(range(made["n_mag"]))


def test_ground_truth_and_tracker_angles_agree(sim_log, sim_rrd):
    """The trackers mapped through the simulator's true mounting give the true angles back."""
    _, made = sim_log
    out, _ = sim_rrd
    _, values, _ = read_rrd(out)
    truth = np.array([v[0] for v in values["/angles/q0/truth:Scalars:scalars"]])
    np.testing.assert_allclose(truth, np.degrees(made["q_mag"][:, 0]), atol=1e-9)
    for i in range(3):
        trk = np.array(
            [v[0] for v in values[f"/angles/q{i}/trackers:Scalars:scalars"]], dtype=float
        )
        ok = made["pose_valid"].all(axis=1)
        np.testing.assert_allclose(trk[ok], np.degrees(made["q_trk"][ok, i]), atol=1e-6)
        assert np.all(np.isnan(trk[~ok]))  # lost tracking shows as a gap, not as a wrong angle
    # the ball turns with the truth
    quat = np.array(values["/joint/ball:Transform3D:quaternion"], dtype=float).reshape(-1, 4)
    ang = (Rotation.from_quat(quat).inv() * Rotation.from_euler("xyz", made["q_mag"])).magnitude()
    assert np.max(ang) < 1e-5


def test_tracker_states_are_a_timeline_of_changes(sim_log, sim_rrd):
    _, made = sim_log
    out, _ = sim_rrd
    _, values, _ = read_rrd(out)
    moving = [s[0] for s in values["/state/tracker_moving:StateChange:state"]]
    assert moving == ["Running_OK", "pose invalid: Running_OutOfRange", "Running_OK"]
    base = [s[0] for s in values["/state/tracker_base:StateChange:state"]]
    assert base == ["Running_OK", "disconnected", "Running_OK"]
    rel = [s[0] for s in values["/state/relative_pose:StateChange:state"]]
    assert rel == ["valid", "invalid", "valid", "invalid", "valid"]


def blueprint_views(path: Path) -> dict[str, str]:
    """origin -> view class of every view in the file's (single) blueprint."""
    reader = rrc.RrdReader(path)
    (bp,) = reader.blueprints()
    origin: dict[str, str] = {}
    kind: dict[str, str] = {}
    for chunk in reader.stream(store=bp):
        batch = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in batch.schema.names:
            origin[chunk.entity_path] = batch.column("ViewBlueprint:space_origin").to_pylist()[-1][
                0
            ]
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            kind[chunk.entity_path] = batch.column("ViewBlueprint:class_identifier").to_pylist()[
                -1
            ][0]
    return {origin[e]: kind[e] for e in origin}


def test_the_default_layout_is_saved_with_the_recording(sim_rrd):
    out, _ = sim_rrd
    assert len(rrc.RrdReader(out).recordings()) == 1
    views = blueprint_views(out)
    assert views["/joint"] == "3D" and views["/world"] == "3D"
    assert [views[f"/magnetic/s{k}"] for k in range(4)] == ["TimeSeries"] * 4
    assert [views[f"/angles/q{i}"] for i in range(3)] == ["TimeSeries"] * 3
    assert views["/state"] == "StateTimeline"
    assert views["/metadata/session"] == "TextDocument" and views["/events"] == "TextLog"
    assert "/error" not in views  # no predictions, no error plot


def test_uncalibrated_real_log_uses_raw_relative_orientation_and_says_so(tmp_path):
    """A real log without a calibration: no truth, the ball follows the raw relative orientation."""
    log_path = tmp_path / "real.mcap"
    made = write_log(log_path, duration_s=1.0, faults=False, with_truth=False)
    from joint_calib.viz.review import build_review, save_review

    review = build_review(log_path)
    out = save_review(review, tmp_path / "real.rrd")
    rows, values, static = read_rrd(out)
    assert "/angles/q0/truth" not in rows and "/angles/q0/trackers" not in rows
    assert rows["/angles/q0/trackers_uncalibrated"] == made["n_trk"]
    quat = np.array(values["/joint/ball:Transform3D:quaternion"], dtype=float).reshape(-1, 4)
    raw = MOUNT_X * Rotation.from_euler("xyz", made["q_trk"]) * MOUNT_Y
    assert np.max((Rotation.from_quat(quat).inv() * raw).magnitude()) < 1e-5
    assert any("uncalibrated" in n for n in review.notes)
    label = next(iter(static["/joint/ball/sphere"]))
    assert label  # the sphere carries its label (checked in text below)
    text = subprocess.run(
        [RERUN, "rrd", "print", "-v", str(out)], capture_output=True, text=True, timeout=60
    ).stdout
    assert "uncalibrated" in text


def test_calibration_file_maps_relative_orientation_to_joint_angles(tmp_path):
    log_path = tmp_path / "real.mcap"
    made = write_log(log_path, duration_s=1.0, faults=False, with_truth=False)
    cal = tmp_path / "mounting.json"
    cal.write_text(
        json.dumps(
            {
                "mounting": {
                    "mount_base_quat": MOUNT_X.as_quat().tolist(),
                    "mount_moving_quat": MOUNT_Y.as_quat().tolist(),
                }
            }
        )
    )
    out = tmp_path / "real.rrd"
    proc = run_cli(
        "viz", str(log_path), "--calibration", str(cal), "--save", str(out), timeout=120, cwd=REPO
    )
    assert proc.returncode == 0, proc.stderr
    _, values, _ = read_rrd(out)
    q1 = np.array([v[0] for v in values["/angles/q1/trackers:Scalars:scalars"]], dtype=float)
    np.testing.assert_allclose(q1, np.degrees(made["q_trk"][:, 1]), atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 63), min_size=0, max_size=40))
def test_status_labels_name_every_bit_and_ok_only_for_zero(bits):
    status = np.array(bits, dtype=np.uint32)
    labels = sensor_status_labels(status)
    assert len(labels) == len(status)
    assert np.all((labels == "ok") == (status == 0))
    for lab, s in zip(labels, status, strict=True):
        if s:
            assert lab.count("+") == bin(int(s)).count("1") - 1


@settings(max_examples=30, deadline=None)
@given(st.lists(st.sampled_from(["a", "b", "c"]), min_size=0, max_size=50))
def test_state_changes_counts_runs(labels):
    arr = np.array(labels, dtype=str)
    runs = (
        0 if not labels else 1 + sum(1 for x, y in zip(labels, labels[1:], strict=False) if x != y)
    )
    assert state_changes(arr) == runs


def test_tracker_labels_prefer_disconnected_over_invalid():
    lab = tracker_state_labels(
        np.array([True, True, False]), np.array([True, False, False]), np.array([200, 201, 1])
    )
    assert lab.tolist() == ["Running_OK", "pose invalid: Running_OutOfRange", "disconnected"]


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-2.5, 2.5), min_size=3, max_size=3))
def test_mounting_inverts_the_frame_chain(q):
    """R_rel = X · R(q) · Y, so the mounting maps it back to R(q) for any joint pose."""
    rel = (MOUNT_X * Rotation.from_euler("xyz", q) * MOUNT_Y).as_quat()[None]
    m = Mounting(MOUNT_X.as_quat(), MOUNT_Y.as_quat(), "test")
    back = m.joint_rotation(rel)
    assert (back.inv() * Rotation.from_euler("xyz", q)).magnitude()[0] < 1e-9


def _error_line(r: CliResult) -> str:
    """The CLI's user error: exit 2, no traceback, one `error:` line (after any progress lines)."""
    assert r.code == 2, r.err
    assert "Traceback" not in r.err
    errors = [line for line in r.err.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and r.err.strip().splitlines()[-1] == errors[0]
    return errors[0]


def test_bad_inputs_are_one_line_errors(tmp_path, sim_log, capsys):
    def run(*args: str) -> str:
        return _error_line(cli(capsys, "viz", *args))

    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    assert "not an MCAP file" in run(str(not_mcap), "--save", str(tmp_path / "x.rrd"))
    assert "no such log file" in run(str(tmp_path / "nothing.mcap"))
    empty_dir = tmp_path / "ds"
    empty_dir.mkdir()
    assert "info.json" in run(str(empty_dir), "--save", str(tmp_path / "x.rrd"))
    log_path, _ = sim_log
    assert ".rrd" in run(str(log_path), "--save", str(tmp_path / "x.txt"))
    under_a_file = tmp_path / "x.txt"
    under_a_file.write_text("a file, not a folder")
    assert "is a file, not a folder" in run(str(log_path), "-o", str(under_a_file / "x.rrd"))
    bad_cal = tmp_path / "cal.json"
    bad_cal.write_text('{"x": 1}')
    assert "mount_base_quat" in run(
        str(log_path), "--calibration", str(bad_cal), "--save", str(tmp_path / "y.rrd")
    )
    assert not (tmp_path / "y.rrd").exists()
    assert "no such rig file" in run(
        str(log_path), "--rig", str(tmp_path / "none.toml"), "--save", str(tmp_path / "r.rrd")
    )
    assert (
        "choose one of"
        in cli(capsys, "viz", str(log_path), "--save", str(tmp_path / "z.rrd"), "--serve").err
    )


def test_spawn_without_a_display_says_what_to_do_instead(sim_log):
    log_path, _ = sim_log
    env = {
        k: v for k, v in __import__("os").environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")
    }
    proc = subprocess.run(
        [sys.executable, "-m", "joint_calib", "viz", str(log_path), "--spawn"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
        env=env,
    )
    line = _error_line(CliResult(proc.returncode, proc.stdout, proc.stderr))
    assert "--serve" in line and "-o OUT.rrd" in line


# ---- datasets and predictions ----------------------------------------------------------------


def make_dataset_frames(n: int = 400, episodes: int = 2) -> pd.DataFrame:
    """Dataset rows (the calibrate contract) with a known split, flags and gaps in the truth."""
    t_s = np.arange(n) / 65.0
    episode = (
        (np.arange(n) >= n // episodes).astype(np.int32) if episodes == 2 else np.zeros(n, np.int32)
    )
    time_ns = (
        T0 + (t_s * 1e9).astype(np.int64) + episode.astype(np.int64) * 5_000_000_000
    )  # a gap between episodes
    q = joint_angles(t_s)
    quat = euler_to_quat(q)
    split = np.array(["train"] * n, dtype=object)
    split[int(0.6 * n) : int(0.62 * n)] = "guard"
    split[int(0.62 * n) : int(0.8 * n)] = "val"
    split[int(0.8 * n) :] = "test"
    cols: dict[str, np.ndarray] = {
        "episode_index": episode,
        "frame_index": np.concatenate(
            [np.arange(np.sum(episode == e)) for e in range(episodes)]
        ).astype(np.int64),
        "time_ns": time_ns,
        "timestamp": t_s,
        "split": split,
    }
    for k in range(4):
        for j, a in enumerate("xyz"):
            cols[f"mag_s{k}_{a}"] = (15 * np.sin(q[:, j] * (k + 1) + j)).astype(np.float32)
        cols[f"mag_s{k}_ok"] = np.ones(n, bool)
    cols["mag_s2_ok"][50:55] = False
    cols["mag_s2_x"][52] = np.nan
    for i in range(3):
        cols[f"target_q{i}"] = q[:, i] + 0.01
        cols[f"q{i}"] = q[:, i]
    for j, c in enumerate(["quat_x", "quat_y", "quat_z", "quat_w"]):
        cols[c] = quat[:, j]
    gt = np.ones(n, bool)
    gt[100:110] = False
    cols["gt_valid"] = gt
    return pd.DataFrame(cols)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory):
    from joint_calib.calibrate.dataset import write_dataset

    path = tmp_path_factory.mktemp("vizds") / "ds"
    frames = make_dataset_frames()
    rig = load_rig()
    ds = write_dataset(path, frames, {"rig": rig.to_dict(), "source": "synthetic"})
    return ds


def test_dataset_shows_truth_split_and_flags(dataset, tmp_path):
    out = tmp_path / "ds.rrd"
    proc = run_cli("viz", str(dataset.path), "--save", str(out), timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert (
        subprocess.run(
            [RERUN, "rrd", "verify", str(out)], capture_output=True, timeout=60
        ).returncode
        == 0
    )
    rows, values, static = read_rrd(out)
    frames = dataset.frames
    n = len(frames)
    for k in range(4):
        assert rows[f"/magnetic/s{k}/field"] == n
    assert rows["/magnetic/s2/faults"] == 5 and "/magnetic/s0/faults" not in rows
    for i in range(3):
        assert rows[f"/angles/q{i}/truth"] == rows[f"/angles/q{i}/target"] == n
    truth = np.array([v[0] for v in values["/angles/q1/truth:Scalars:scalars"]], dtype=float)
    gt = frames["gt_valid"].to_numpy()
    np.testing.assert_allclose(truth[gt], np.degrees(frames["q1"].to_numpy()[gt]))
    assert np.all(np.isnan(truth[~gt]))  # invalid ground truth is a gap
    split = [s[0] for s in values["/state/split:StateChange:state"]]
    assert split == ["train", "guard", "val", "test"]
    assert [s[0] for s in values["/state/episode:StateChange:state"]] == ["episode 0", "episode 1"]
    assert [s[0] for s in values["/state/ground_truth:StateChange:state"]] == [
        "valid",
        "invalid",
        "valid",
    ]
    assert [s[0] for s in values["/state/sensor_s2:StateChange:state"]] == ["ok", "flagged", "ok"]
    # log_time is the dataset's clock; frame the row number in time order
    assert values["/angles/q0/truth:log_time"] == frames["time_ns"].tolist()
    assert values["/angles/q0/truth:frame"] == list(range(n))
    assert rows["/joint/ball"] == n and "TextDocument:text" in static["/metadata/dataset"]
    views = blueprint_views(out)
    assert (
        views["/state"] == "StateTimeline"
        and "/world" not in views
        and views["/metadata/dataset"] == "TextDocument"
    )


def write_predictions_for(
    frames: pd.DataFrame, path: Path, *, with_truth: bool, offset_deg: float = 3.0
) -> np.ndarray:
    """Predictions off the truth by a rotation of ``offset_deg`` about x (the
    first 5 rows: none yet)."""
    from joint_calib.train.predictions import predictions_frame, write_predictions

    truth = Rotation.from_quat(frames[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy())
    pred = truth * Rotation.from_euler("x", offset_deg, degrees=True)
    q, quat = pred.as_euler("xyz"), pred.as_quat()
    quat[quat[:, 3] < 0] *= -1
    q[:5], quat[:5] = np.nan, np.nan  # a window model has no prediction for its first samples
    df = predictions_frame(
        frames["episode_index"].to_numpy(),
        frames["frame_index"].to_numpy(),
        frames["time_ns"].to_numpy(),
        frames["timestamp"].to_numpy(),
        q,
        quat,
        np.full(len(frames), np.nan),
    )
    if with_truth:
        for c in ["q0", "q1", "q2", "gt_valid", "split"]:
            df[c] = frames[c].to_numpy()
        err = np.full(len(df), offset_deg)
        err[:5] = np.nan
        err[~frames["gt_valid"].to_numpy()] = np.nan
        df["error_deg"] = err
    write_predictions(
        path, df, {"model": "lstm", "model_dir": "models/x", "source": "synthetic"}, force=True
    )
    return quat


def test_predictions_on_a_dataset_add_angles_error_and_a_second_ball(dataset, tmp_path):
    pred_path = tmp_path / "pred.parquet"
    quat = write_predictions_for(dataset.frames, pred_path, with_truth=True)
    out = tmp_path / "pred.rrd"
    proc = run_cli(
        "viz",
        str(dataset.path),
        "--predictions",
        str(pred_path),
        "--save",
        str(out),
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    rows, values, static = read_rrd(out)
    n = len(dataset.frames)
    for i in range(3):
        assert rows[f"/angles/q{i}/predicted"] == n
    assert rows["/error/geodesic_deg"] == n
    err = np.array([v[0] for v in values["/error/geodesic_deg:Scalars:scalars"]], dtype=float)
    assert np.nanmax(np.abs(err - 3.0)) < 1e-9 and np.isnan(err[:5]).all()
    assert rows["/joint/ball_predicted"] == n - 5  # rows without a prediction draw no ball
    got = np.array(values["/joint/ball_predicted:Transform3D:quaternion"], dtype=float).reshape(
        -1, 4
    )
    assert np.max((Rotation.from_quat(got).inv() * Rotation.from_quat(quat[5:])).magnitude()) < 1e-5
    assert "/error/pred_std" not in rows  # all NaN: an LSTM gives no uncertainty
    views = blueprint_views(out)
    assert views["/error"] == "TimeSeries" and views["/metadata/predictions"] == "TextDocument"
    assert "Ellipsoids3D:fill_mode" in static["/joint/ball_predicted/sphere"]
    # predictions on the same clock line up with the dataset's frames
    assert values["/angles/q0/predicted:frame"] == list(range(n))


def test_predictions_on_a_log_are_compared_with_its_truth(sim_log, tmp_path):
    """Predictions without truth columns (predicted on a log): the error comes
    from the log's truth."""
    log_path, made = sim_log
    log = read_log(log_path)
    st_ = log.stream(TOPIC_SIM_TRUTH)
    frames = pd.DataFrame(
        {
            "episode_index": np.zeros(len(st_), np.int32),
            "frame_index": np.arange(len(st_)),
            "time_ns": st_.log_time_ns,
            "timestamp": (st_.log_time_ns - st_.log_time_ns[0]) / 1e9,
            **{
                c: st_["quat"][:, j] for j, c in enumerate(["quat_x", "quat_y", "quat_z", "quat_w"])
            },
        }
    )
    pred_path = tmp_path / "pred_log.parquet"
    write_predictions_for(frames, pred_path, with_truth=False, offset_deg=5.0)
    out = tmp_path / "pred_log.rrd"
    proc = run_cli(
        "viz",
        str(log_path),
        "--predictions",
        str(pred_path),
        "--save",
        str(out),
        timeout=120,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    rows, values, _ = read_rrd(out)
    err = np.array([v[0] for v in values["/error/geodesic_deg:Scalars:scalars"]], dtype=float)
    assert len(err) == made["n_mag"] and np.isnan(err[:5]).all()
    np.testing.assert_allclose(err[5:], 5.0, atol=1e-6)


def test_a_file_that_is_not_predictions_is_a_one_line_error(dataset, tmp_path, capsys):
    bogus = tmp_path / "bogus.parquet"
    dataset.frames.to_parquet(bogus)
    line = _error_line(
        cli(
            capsys,
            "viz",
            str(dataset.path),
            "--predictions",
            str(bogus),
            "--save",
            str(tmp_path / "b.rrd"),
        )
    )
    assert "predictions" in line


def test_predictions_of_another_session_are_a_one_line_error(dataset, tmp_path, capsys):
    # they used to be drawn (and scored against the nearest, far-away, ground-truth sample) silently
    frames = dataset.frames.copy()
    span = int(frames["time_ns"].max() - frames["time_ns"].min())
    elsewhere = frames.assign(time_ns=frames["time_ns"] + span + 10**9)
    pred_path = tmp_path / "other.parquet"
    write_predictions_for(elsewhere, pred_path, with_truth=False)
    out = tmp_path / "o.rrd"
    line = _error_line(
        cli(capsys, "viz", str(dataset.path), "--predictions", str(pred_path), "--save", str(out))
    )
    assert "span no time of the reviewed source" in line and str(pred_path) in line
    assert not out.exists()
    # overlapping only in part (a prediction run cut short) is still this session's
    half = frames.iloc[: len(frames) // 2]
    write_predictions_for(half, pred_path, with_truth=False)
    assert (
        cli(
            capsys, "viz", str(dataset.path), "--predictions", str(pred_path), "--save", str(out)
        ).code
        == 0
    )


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # `rerun --save` stopped by SIGTERM
def test_serve_hands_the_whole_recording_to_a_browser_and_stops_on_sigterm(sim_log, tmp_path):
    """--serve: a web viewer page, and a gRPC stream that a viewer (here
    `rerun --save`) receives."""
    import os
    import signal
    import urllib.request

    log_path, made = sim_log
    grpc_port, web_port, viewer_port = _free_port(), _free_port(), _free_port()
    proc = start_cli(
        "viz", log_path, "--serve", "--host", "localhost", "--grpc-port", grpc_port,
        "--web-port", web_port,
    )  # fmt: skip
    try:
        line = ""
        while "open http" not in line:
            line = proc.stdout.readline()
            assert line, proc.stderr.read()
        url = line.split("open ", 1)[1].strip()
        assert url.startswith(
            f"http://localhost:{web_port}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc_port}"
        )
        page = urllib.request.urlopen(f"http://localhost:{web_port}/", timeout=10).read().decode()
        assert "re_viewer" in page  # the Rerun web viewer's bundle
        got = tmp_path / "served.rrd"
        viewer = subprocess.Popen(
            [
                RERUN,
                f"rerun+http://localhost:{grpc_port}/proxy",
                "--save",
                str(got),
                "--port",
                str(viewer_port),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            for _ in range(40):  # until every magnetic row has arrived
                time.sleep(0.5)
                if got.exists() and got.stat().st_size > 0:
                    try:
                        rows, _, _ = read_rrd(got)
                    except Exception:  # noqa: BLE001 - a partly written file
                        continue
                    if rows.get("/magnetic/s0/field") == made["n_mag"]:
                        break
        finally:
            viewer.send_signal(signal.SIGTERM)
            viewer.wait(10)
        rows, _, _ = read_rrd(got)
        assert (
            rows["/magnetic/s0/field"] == made["n_mag"]
            and rows["/world/tracker_moving"] == made["n_trk"]
        )
    finally:
        os.kill(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "stopped" in err


def test_serve_on_a_busy_port_is_a_one_line_error(sim_log, capsys):
    import socket

    log_path, _ = sim_log
    with socket.socket() as busy:
        busy.bind(("0.0.0.0", 0))
        busy.listen()
        port = busy.getsockname()[1]
        line = _error_line(
            cli(
                capsys,
                "viz",
                str(log_path),
                "--serve",
                "--grpc-port",
                str(port),
                "--web-port",
                str(_free_port()),
            )
        )
    assert f"port {port}" in line and "--grpc-port" in line


@pytest.mark.parametrize("name", ["faulty.mcap", "truncated.mcap"])
def test_sample_logs_convert_with_one_row_per_message(name, tmp_path):
    """The committed sample logs (recordings/): every message of every viewed channel arrives."""
    log_path = REPO / "recordings" / name
    assert log_path.exists(), f"{log_path} missing (python recordings/make_recordings.py)"
    out = tmp_path / "sample.rrd"
    proc = run_cli("viz", str(log_path), "--save", str(out), timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert (
        subprocess.run(
            [RERUN, "rrd", "verify", str(out)], capture_output=True, timeout=60
        ).returncode
        == 0
    )
    log = read_log(log_path)
    rows, _, _ = read_rrd(out)
    mag = log.stream(TOPIC_MAGNETIC)
    for k in range(mag["field_mT"].shape[1]):
        assert rows[f"/magnetic/s{k}/field"] == len(mag)
        assert rows.get(f"/magnetic/s{k}/faults", 0) == int(np.count_nonzero(mag["status"][:, k]))
    assert rows["/angles/q0/target"] == len(log.stream(TOPIC_TARGET))
    assert rows["/joint/ball"] == len(log.stream(TOPIC_SIM_TRUTH))
    assert rows["/world/tracker_base"] == len(log.stream(TOPIC_TRACKER_BASE))
    assert rows["/angles/q0/trackers"] == len(log.stream(TOPIC_TRACKER_RELATIVE))
    if name == "faulty.mcap":
        assert (
            sum(rows.get(f"/magnetic/s{k}/faults", 0) for k in range(4)) > 0
        )  # the faults are there to see
    else:
        assert not log.recovery.complete and "truncated" in proc.stderr


# ---- the output option: -o (alias --save), --force, whole or absent ----------------------------


def _leftovers(folder: Path) -> list[str]:
    """Hidden temporary or lock files an interrupted write would leave."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_output_refuses_to_overwrite_without_force_and_creates_a_missing_folder(tmp_path, capsys):
    log_path = RECORDINGS / "faulty.mcap"
    out = tmp_path / "new" / "folder" / "faulty.rrd"
    first = cli(capsys, "viz", log_path, "-o", out)
    assert first.code == 0, first.err
    before = out.read_bytes()
    refused = _error_line(cli(capsys, "viz", log_path, "--save", out))
    assert "already exists" in refused and "--force" in refused
    assert out.read_bytes() == before  # untouched
    again = cli(capsys, "viz", log_path, "--save", out, "--force")  # --save is -o's alias
    assert again.code == 0, again.err
    assert read_rrd(out)[0] == read_rrd(tmp_path / "new" / "folder" / "faulty.rrd")[0]
    assert _leftovers(out.parent) == []


def test_a_recording_is_written_while_it_is_built_and_equals_the_buffered_one(
    tmp_path, monkeypatch
):
    """`viz -o` streams: the log's streams are on disk before the build ends (the recording is
    never held whole in memory), and the file holds what the buffered path saves, row for row."""
    import joint_calib.viz.review as review
    from joint_calib.viz.log_view import WindowedLog

    log_path = RECORDINGS / "faulty.mcap"
    out = tmp_path / "streamed.rrd"
    sizes: list[int] = []
    finish = WindowedLog.finish

    def after_the_windows(self):  # called once every window has been sent
        self.sender.rec.flush()
        sizes.extend(p.stat().st_size for p in tmp_path.glob(".streamed.rrd.tmp-*"))
        return finish(self)

    monkeypatch.setattr(WindowedLog, "finish", after_the_windows)
    streamed, written = review.write_review(log_path, out, recording_id="same")
    assert written == out and len(sizes) == 1 and sizes[0] > out.stat().st_size // 2
    buffered = review.save_review(
        review.build_review(log_path, recording_id="same"), tmp_path / "buffered.rrd"
    )
    assert streamed.rows == review.build_review(log_path).rows
    (rows, values, static), (rows_b, values_b, static_b) = read_rrd(out), read_rrd(buffered)
    assert rows == rows_b and static == static_b
    for entity, got in values.items():  # the same values; the order of chunks may differ
        assert sorted(map(repr, got)) == sorted(map(repr, values_b[entity])), entity
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("window_s", [0.37, 7.0])
def test_a_log_sent_in_time_windows_equals_the_whole_log_sent_at_once(
    tmp_path, monkeypatch, window_s
):
    """`viz -o` reads and sends a log window by window; with many short windows (boundaries
    through fault runs, state changes and tracker polls) the file holds what the log read whole
    gives: the same entities, rows, values and both timelines, no row dropped or repeated."""
    windows = _windowed_equals_whole(RECORDINGS / "faulty.mcap", tmp_path, monkeypatch, window_s)
    assert len(windows) >= 5 and sum(windows) > 0  # a window holds a chunk (3 s here) at least


def test_windows_of_a_real_log_and_of_one_without_magnetic_readings(tmp_path, monkeypatch):
    """A real rig's log (no simulator truth: the trackers' raw orientation is the ball's) and a
    log without /magnetic (each stream's frame is then its row number, counted across windows)
    are sent window by window as they are sent whole."""
    real = tmp_path / "real.mcap"
    write_log(real, duration_s=30.0, with_truth=False)
    assert len(_windowed_equals_whole(real, tmp_path / "a", monkeypatch, 1.0)) >= 3
    rng = np.random.default_rng(5)
    bare = tmp_path / "trackers-only.mcap"
    with LogWriter(bare, chunk_size=4096) as w:
        for b in range(10):
            t = T0 + b * 1_000_000_000 + np.arange(90) * 11_000_000
            pos = rng.normal(0, 1, (90, 2, 3))
            quat = Rotation.random(180, random_state=b).as_quat().reshape(90, 2, 4)
            valid = rng.random((90, 2)) > 0.1
            result = np.full((90, 2), TRACKING_RUNNING_OK, np.int32)
            w.write_trackers(TrackerBatch(t, t, pos, quat, valid, np.ones((90, 2), bool), result))
            w.write_targets(TargetBatch(t, t, rng.uniform(-1, 1, (90, 3))))
    assert len(_windowed_equals_whole(bare, tmp_path / "b", monkeypatch, 1.0)) >= 5


def _windowed_equals_whole(log_path: Path, folder: Path, monkeypatch, window_s: float) -> list:
    """Write ``log_path``'s review window by window and whole; assert they hold the same; return
    the rows of each window sent."""
    import joint_calib.viz.review as review
    from joint_calib.viz.log_view import WindowedLog

    folder.mkdir(exist_ok=True)
    windows: list[int] = []
    send = WindowedLog.send

    def counted(self, streams):
        windows.append(sum(len(s) for s in streams.values()))
        return send(self, streams)

    monkeypatch.setattr(WindowedLog, "send", counted)
    streamed, out = review.write_review(
        log_path, folder / "windows.rrd", recording_id="same", window_s=window_s
    )
    monkeypatch.setattr(WindowedLog, "send", send)
    whole = review.build_review(read_log(log_path, topics=VIEWED_TOPICS), recording_id="same")
    buffered = review.save_review(whole, folder / "whole.rrd")
    assert streamed.rows == whole.rows and sum(whole.rows.values()) > 0
    (rows, values, static), (rows_b, values_b, static_b) = read_rrd(out), read_rrd(buffered)
    assert rows == rows_b and static == static_b
    assert set(values) == set(values_b)
    for entity, got in values.items():  # the order of chunks differs: compare as multisets
        assert sorted(map(repr, got)) == sorted(map(repr, values_b[entity])), entity
    assert _static_values(out) == _static_values(buffered)  # the session page, paths, layout
    return windows


def test_an_interrupt_between_windows_leaves_the_old_recording_and_no_temporary(
    tmp_path, monkeypatch
):
    """Ctrl-C while the windows are being sent (the recording under way in its temporary
    sibling): the old output stays as it was, and no temporary, lock or pipe is left."""
    import joint_calib.viz.review as review
    from joint_calib.viz.log_view import WindowedLog

    out = tmp_path / "faulty.rrd"
    out.write_bytes(b"the old recording")
    sent: list[int] = []
    send = WindowedLog.send

    def interrupted(self, streams):
        if len(sent) == 3:
            assert list(tmp_path.glob(".faulty.rrd.tmp-*"))  # the new recording is under way
            raise KeyboardInterrupt
        sent.append(1)
        return send(self, streams)

    monkeypatch.setattr(WindowedLog, "send", interrupted)
    with pytest.raises(KeyboardInterrupt):
        review.write_review(RECORDINGS / "faulty.mcap", out, force=True, window_s=1.0)
    assert out.read_bytes() == b"the old recording"
    assert _leftovers(tmp_path) == []


def _static_values(path: Path) -> dict[str, str]:
    """Each static entity's last logged components, as text."""
    out: dict[str, str] = {}
    for chunk in rrc.RrdReader(path).stream():
        if chunk.is_static and not chunk.entity_path.startswith("/__"):
            batch = chunk.to_record_batch()
            comps = [
                f.name for f in batch.schema if (f.metadata or {}).get(b"rerun:kind") == b"data"
            ]
            for c in comps:
                out[f"{chunk.entity_path}:{c}"] = repr(batch.column(c).to_pylist()[-1])
    return out


def test_output_checks_come_before_the_conversion(tmp_path, capsys, monkeypatch):
    """A bad -o fails at once: the (slow) conversion of the log never starts."""
    import joint_calib.viz.review as review

    def never(*args, **kwargs):
        raise AssertionError("the log was converted before -o was checked")

    monkeypatch.setattr(review, "build_review", never)
    log_path = RECORDINGS / "faulty.mcap"
    existing = tmp_path / "old.rrd"
    existing.write_bytes(b"old")
    assert "already exists" in _error_line(cli(capsys, "viz", log_path, "-o", existing))
    assert ".rrd" in _error_line(cli(capsys, "viz", log_path, "-o", tmp_path / "x.png"))
    assert "folder" in _error_line(cli(capsys, "viz", log_path, "-o", tmp_path))
    assert existing.read_bytes() == b"old"


def test_a_full_disk_is_one_line_and_leaves_the_old_recording(tmp_path, capsys, monkeypatch):
    """The SDK's file sink writes into a pipe and this process writes the output file, so a full
    disk (here: half of a write, then ENOSPC) is one line, no temporary file stays and the old
    output survives."""
    import errno

    import joint_calib.viz.review as review

    log_path = RECORDINGS / "faulty.mcap"
    out = tmp_path / "faulty.rrd"
    out.write_bytes(b"the old recording")

    def full_disk(fh, data):
        fh.write(data[: len(data) // 2])
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(review, "write_all", full_disk)
    line = _error_line(cli(capsys, "viz", log_path, "-o", out, "--force"))
    assert "no space left" in line
    assert out.read_bytes() == b"the old recording"
    assert _leftovers(tmp_path) == []


def _mount_tmpfs(where: Path, *options: str) -> bool:
    where.mkdir()
    opts = ",".join(("size=256k", *options))
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True
    )
    return proc.returncode == 0


@pytest.fixture
def small_disk(tmp_path):
    """A real 256 KiB file system (needs the right to mount; skipped elsewhere)."""
    where = tmp_path / "small"
    if not _mount_tmpfs(where):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    yield where
    subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_a_really_full_disk_does_not_hang(small_disk):
    """On a real full file system (the recording is 3 MB, the disk 256 KiB), in a subprocess with
    a timeout: the SDK's file sink used to hang here."""
    out = small_disk / "faulty.rrd"
    proc = run_cli("viz", RECORDINGS / "faulty.mcap", "-o", out, timeout=60, cwd=REPO)
    line = _error_line(CliResult(proc.returncode, proc.stdout, proc.stderr))
    assert "no space left" in line
    assert list(small_disk.iterdir()) == []


def test_a_read_only_folder_is_one_line(tmp_path, capsys):
    import os

    if os.geteuid() == 0:  # root writes anywhere: use a read-only file system instead
        folder = tmp_path / "ro"
        if not _mount_tmpfs(folder, "ro"):
            pytest.skip("cannot mount a read-only tmpfs here")
    else:
        folder = tmp_path / "ro"
        folder.mkdir()
        folder.chmod(0o555)
    try:
        line = _error_line(cli(capsys, "viz", RECORDINGS / "faulty.mcap", "-o", folder / "f.rrd"))
        assert "not writable" in line or "not allowed" in line
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", "-l", str(folder)], capture_output=True)
        else:
            folder.chmod(0o755)


def test_serve_web_port_is_not_rosbridges(capsys):
    from joint_calib.viz.cli import DEFAULT_WEB_PORT, viz

    option = next(p for p in viz.params if p.name == "web_port")
    assert option.default == DEFAULT_WEB_PORT != 9090
    assert DEFAULT_WEB_PORT != next(p for p in viz.params if p.name == "grpc_port").default
    assert str(DEFAULT_WEB_PORT) in cli(capsys, "viz", "--help").out
