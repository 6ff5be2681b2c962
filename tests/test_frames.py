"""The ground truth's frame: what an import says it is, how calibrate finds the joint's frame from
the field when the log has no targets, and what happens where it cannot.

A legacy text log's quaternion is a tracker's pose with the two mounting rotations in it
(``R_rel = X · R(q) · Y``), in the base tracker's frame or the world's; only the joint's own
orientation may be trained on as joint angles, and only a model trained on it may be published as
the robot's joint angles.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from joint_calib.calibrate.mounting import calibrate_mounting_from_field, predicted_field
from joint_calib.collect.log_format import read_log
from joint_calib.collect.sim import SimRun, simulate
from joint_calib.collect.text_log import relative_poses, world_poses, write_text_log
from joint_calib.errors import UserError
from joint_calib.field import Geometry
from joint_calib.rig import load_rig
from joint_calib.rotations import euler_to_quat
from tests.helpers import cli

LEGACY = "sim-roboy-legacy"


@pytest.fixture(scope="module")
def session() -> SimRun:
    return simulate(load_rig(LEGACY), 31, 90.0)


def _text_log(run: SimRun, path: Path, truth: str) -> Path:
    poses = relative_poses if truth == "tracker-relative" else world_poses
    quat, pos, valid = poses(run.trackers)
    write_text_log(run.magnetic, run.trackers.log_time_ns, quat, pos, valid, path, seed=1)
    return path


def _gt_error_deg(run: SimRun, ds: Path) -> np.ndarray:
    """Each valid row's ground truth against the simulator's joint orientation at the instant
    the tracker poses describe (the polls' receive times, as the text rows carry them)."""
    from joint_calib.calibrate.dataset import load_dataset

    trk = run.trackers
    t, idx = np.unique(trk.log_time_ns, return_index=True)
    true = Rotation.from_quat(euler_to_quat(trk.truth.q, "xyz"))[idx]
    f = load_dataset(ds).frames
    ft = f["time_ns"].to_numpy()
    ok = f["gt_valid"].to_numpy() & (ft >= t[0]) & (ft <= t[-1])
    got = Rotation.from_quat(f[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy()[ok])
    return np.degrees((got.inv() * Slerp(t, true)(ft[ok])).magnitude())


@pytest.mark.parametrize("truth", ["tracker-relative", "tracker-world"])
def test_tracker_frame_text_log_aligns_in_the_joints_frame(
    session: SimRun, truth: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's legacy round trip: no mapping, no rig but the preset's nominal layout."""
    src = _text_log(session, tmp_path / "legacy.log", truth)
    log, ds = tmp_path / "legacy.mcap", tmp_path / "ds"
    r = cli(capsys, "import", src, "-o", log, "--rig", LEGACY)
    assert r.code == 0, r.err
    assert f"ground truth frame: {truth} (a quaternion with a position" in r.err
    meta = read_log(log).metadata["import"]
    assert meta["ground_truth_frame"] == truth
    assert "/joint/orientation" not in read_log(log).streams  # never the joint's orientation
    r = cli(capsys, "align", log, "-o", ds)
    assert r.code == 0, r.err
    assert "in the joint's frame" in r.err
    info = json.loads((ds / "meta" / "info.json").read_text())
    entry = info["calibration"]["logs"][0]
    assert info["ground_truth"]["frame"] == "joint" and entry["source_frame"] == truth
    assert entry["mounting"]["identified_by"] == "field"
    assert entry["mounting"]["field_fit"]["field_r2"] > 0.95
    err = _gt_error_deg(session, ds)
    assert np.median(err) < 1.0  # the quaternion as written: ~77° median
    # the moving mounting against the simulator's (world: the base tracker is the world's origin)
    y = Rotation.from_quat(entry["mounting"]["mount_moving_quat"])
    assert np.degrees((session.world.mount_moving.inv() * y).magnitude()) < 1.0


def test_joint_frame_text_log_skips_the_mounting(
    session: SimRun, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Joint angles in a text log are the joint's frame: stored and used as they are."""
    mag = session.magnetic
    t = mag.log_time_ns
    trk = session.trackers
    q = trk.truth.q[np.clip(np.searchsorted(trk.log_time_ns, t), 0, len(trk) - 1)]
    body = np.c_[(t - t[0]) / 1e9, q, mag.field_mT.reshape(len(t), -1)]
    header = "time q0 q1 q2 " + " ".join(f"mx{k} my{k} mz{k}" for k in range(3))
    src = tmp_path / "joint.log"
    src.write_text(header + "\n" + "\n".join(" ".join(repr(float(v)) for v in row) for row in body))
    r = cli(capsys, "import", src, "-o", tmp_path / "j.mcap")
    assert r.code == 0, r.err
    assert "ground truth frame: joint (Euler angles are the joint's own angles)" in r.err
    log = read_log(tmp_path / "j.mcap")
    assert log.metadata["import"]["ground_truth_frame"] == "joint"
    assert "/joint/orientation" in log.streams and "/tracker/relative" not in log.streams


def test_unidentifiable_frame_stays_the_trackers_and_estimate_refuses(
    session: SimRun, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """No targets and no nominal layout: align keeps the tracker's frame and says so."""
    src = _text_log(session, tmp_path / "legacy.log", "tracker-relative")
    log, ds = tmp_path / "legacy.mcap", tmp_path / "ds"
    assert cli(capsys, "import", src, "-o", log).code == 0  # no rig: no layout
    r = cli(capsys, "align", log, "-o", ds)
    assert r.code == 0, r.err
    assert "cannot be identified" in r.err and "tracker's frame (tracker-relative" in r.err
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["ground_truth"]["frame"] == "tracker-relative"
    # its ground truth is the tracker's pose as written (no mounting applied)
    from joint_calib.calibrate.dataset import load_dataset

    f = load_dataset(ds).frames
    trk = session.trackers
    t, idx = np.unique(trk.log_time_ns, return_index=True)
    rel = Slerp(t, Rotation.from_quat(trk.truth.relative_quat)[idx])
    ft = f["time_ns"].to_numpy()
    ok = f["gt_valid"].to_numpy() & (ft >= t[0]) & (ft <= t[-1])
    got = Rotation.from_quat(f[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy()[ok])
    assert np.median(np.degrees((got.inv() * rel(ft[ok])).magnitude())) < 0.5

    from joint_calib.live.session import check_model_frame

    jp = SimpleNamespace(model_dir="MODEL", rig=load_rig(LEGACY))
    cfg = SimpleNamespace(dataset=SimpleNamespace(ground_truth_frame="tracker-relative"))
    with pytest.raises(UserError, match="--frame tracker"):
        check_model_frame(cfg, jp, "joint")
    assert "not joint angles" in check_model_frame(cfg, jp, "tracker")[0]
    joint_cfg = SimpleNamespace(dataset=SimpleNamespace(ground_truth_frame=None))
    assert check_model_frame(joint_cfg, jp, "joint") == []  # older models: the joint's, as before


def test_old_import_records_read_with_their_frame_stated() -> None:
    from joint_calib.collect.importers.record import FRAME_BEFORE_V3, migrate

    old = {"version": 2, "ground_truth": "joint_orientation"}
    got = migrate(old)  # type: ignore[arg-type]
    assert got["version"] == 3 and got["ground_truth_frame"] == "joint"
    assert got["ground_truth_frame_why"] == FRAME_BEFORE_V3
    assert migrate({"ground_truth": "trackers"})["ground_truth_frame"] == "tracker-relative"  # type: ignore[arg-type,index]
    assert migrate({"ground_truth": "none"})["ground_truth_frame"] is None  # type: ignore[arg-type,index]


_rotations = st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: float(np.linalg.norm(v)) > 0.1
)


@settings(max_examples=25, deadline=None)
@given(gb=_rotations, gs=_rotations, x=_rotations, y=_rotations)
def test_gauge_rotating_layout_and_mountings_together_changes_no_prediction(
    gb: list[float], gs: list[float], x: list[float], y: list[float]
) -> None:
    """Magnets turned by G_b, sensors by G_s, X → X·G_s⁻¹, Y → G_b·Y: the same readings."""
    geom = Geometry.from_rig(load_rig(LEGACY))
    g_b, g_s = Rotation.from_quat(gb), Rotation.from_quat(gs)
    xr, yr = Rotation.from_quat(x), Rotation.from_quat(y)
    rel = Rotation.random(16, random_state=3)
    turned = geom.replace(
        magnet_position_m=g_b.apply(geom.magnet_position_m),
        magnet_rotation=g_b.as_matrix() @ geom.magnet_rotation,
        sensor_position_m=g_s.apply(geom.sensor_position_m),
        sensor_rotation=g_s.as_matrix() @ geom.sensor_rotation,
    )
    np.testing.assert_allclose(
        predicted_field(turned, xr * g_s.inv(), g_b * yr, rel),
        predicted_field(geom, xr, yr, rel),
        atol=1e-9,
    )


def test_field_fit_follows_the_gauge(session: SimRun) -> None:
    """Fitted on a turned layout, the fit finds the turned mountings (it has no preferred frame)."""
    trk = session.trackers
    rel = Rotation.from_quat(trk.quat[:, 0]).inv() * Rotation.from_quat(trk.quat[:, 1])
    mag = session.magnetic
    t = np.clip(mag.log_time_ns, trk.log_time_ns[0], trk.log_time_ns[-1])
    at = Slerp(trk.log_time_ns, rel)(t).as_quat()
    geom = Geometry.from_rig(load_rig(LEGACY))
    g_s = Rotation.from_euler("z", 30, degrees=True)  # the sensors' ring turned by 30°
    turned = geom.replace(
        sensor_position_m=g_s.apply(geom.sensor_position_m),
        sensor_rotation=g_s.as_matrix() @ geom.sensor_rotation,
    )
    ok = mag.status == 0
    est = calibrate_mounting_from_field(
        at, mag.field_mT, ok, turned, noise_floor_mT=0.45, layout=False, max_samples=1500
    )
    x_true = session.world.mount_base * g_s.inv()
    assert np.degrees((x_true.inv() * est.X).magnitude()) < 1.0
    assert est.identified and est.sensors_used == [0, 1]  # the dead sensor is not used


def test_interleaved_static_tracker_is_split_and_its_relative_pose_aligned(
    session: SimRun, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Rows alternating between the moving tracker and a static one in one pose column group
    (no id column): told apart by their poses, the relative pose is the ground truth."""
    quat, pos, valid = world_poses(session.trackers)
    trk = session.trackers
    src = tmp_path / "two.log"
    truth = write_text_log(
        session.magnetic,
        trk.log_time_ns,
        quat,
        pos,
        valid,
        src,
        seed=2,
        static_pose=(trk.quat[:, 0], trk.position_m[:, 0]),
    )
    assert truth.static_row is not None and 0.3 < truth.static_row.mean() < 0.5
    log, ds = tmp_path / "two.mcap", tmp_path / "ds"
    r = cli(capsys, "import", src, "-o", log, "--rig", LEGACY)
    assert r.code == 0, r.err
    assert "two trackers interleaved in one pose column group" in r.err
    m = read_log(log)
    assert m.metadata["import"]["ground_truth_frame"] == "tracker-relative"
    mag = m.stream("/magnetic")
    dur = (mag.log_time_ns[-1] - mag.log_time_ns[0]) / 1e9
    assert abs(dur - truth.duration_s) <= 1e-3 * truth.duration_s
    rel = Rotation.from_quat(m.stream("/tracker/relative")["quat"])
    jumps = np.degrees((rel[1:].inv() * rel[:-1]).magnitude())
    assert np.mean(jumps > 5) < 0.01  # one tracker, not two alternating
    assert len(rel) == int((truth.tracker_row & ~truth.static_row).sum()) + 1
    assert cli(capsys, "align", log, "-o", ds).code == 0
    assert np.median(_gt_error_deg(session, ds)) < 1.0
