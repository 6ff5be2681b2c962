"""The legacy preset's sessions written as the robot's own text logs, imported exactly as a user's
real log (no mapping, no rig), then aligned, trained and evaluated; every figure is checked
against what the simulator wrote and what it knows to be true.

The text logs look like Roboy's 2018 recordings: 3 TLV493D-A1B6 sensors read in 8 bits (one of
them dead), rows alternating between magnetic and tracker updates ~0.1 ms apart, a nanosecond
counter that wraps at 10^9, the tracker quaternion in the same row as the ground truth, and (in
the training style) a header glued to the first data row.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from joint_calib.collect.log_format import read_log
from joint_calib.collect.sim import SimRun, simulate
from joint_calib.collect.text_log import TextLogTruth, relative_poses, write_text_log
from joint_calib.rig import load_rig, rig_from_dict
from tests.helpers import RECORDINGS, cli

LEGACY = "sim-roboy-legacy"
DURATION_S = 150.0
STYLES = [("rviz", False), ("training", False), ("training", True)]


def write_session(run: SimRun, path: Path, style: str, glued: bool) -> TextLogTruth:
    quat, pos, valid = relative_poses(run.trackers)
    return write_text_log(
        run.magnetic,
        run.trackers.log_time_ns,
        quat,
        pos,
        valid,
        path,
        style=style,  # type: ignore[arg-type]
        glue_header=glued,
        seed=3,
    )


@pytest.fixture(scope="module")
def legacy(tmp_path_factory: pytest.TempPathFactory) -> tuple[SimRun, dict[str, TextLogTruth]]:
    d = tmp_path_factory.mktemp("legacy")
    run = simulate(load_rig(LEGACY), 21, DURATION_S)
    logs = {
        f"{style}{'-glued' if glued else ''}": write_session(
            run, d / f"{style}{'-glued' if glued else ''}.log", style, glued
        )
        for style, glued in STYLES
    }
    return run, logs


@pytest.mark.parametrize("name", [f"{s}{'-glued' if g else ''}" for s, g in STYLES])
def test_legacy_text_log_imports_as_written(
    legacy: tuple[SimRun, dict[str, TextLogTruth]],
    name: str,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    run, logs = legacy
    truth = logs[name]
    out = tmp_path / "imported.mcap"
    r = cli(capsys, "import", truth.path, "-o", out)
    assert r.code == 0, r.err
    log = read_log(out)
    mag = log.stream("/magnetic")
    meta = log.metadata["import"]
    details = json.loads(meta["json"])["details"]

    # the duration and every reading's time, exactly: no wrap adds or loses time
    dur = (mag.log_time_ns[-1] - mag.log_time_ns[0]) / 1e9
    assert abs(dur - truth.duration_s) <= 1e-3 * truth.duration_s
    np.testing.assert_array_equal(mag.log_time_ns, truth.magnetic_time_ns)
    assert np.diff(mag.log_time_ns).max() == np.diff(truth.magnetic_time_ns).max()
    assert truth.wraps > 100 and details["time_wraps"] == truth.wraps
    wrap = json.loads(meta["time_wrap"])
    assert wrap["modulus"] == 10**9 and "2^30" in wrap["why"]
    assert f"wrapped {truth.wraps} time(s) (modulus 10^9" in r.err

    # tracker-only rows are not readings: one reading per magnetic row, values as written
    n_rows, n_mag = len(truth.row_time_ns), int(truth.magnetic_row.sum())
    assert n_rows - n_mag > 0.3 * n_rows  # the layout really alternates
    assert len(mag) == n_mag == details["magnetic_rows"]
    np.testing.assert_array_equal(mag["field_mT"], truth.field_mT)
    assert len(mag) == len(run.magnetic)  # every message the host received, repeats too
    assert "change only the ground truth" in r.err

    # the ground truth of the same rows, one clock: a known zero offset for calibrate
    assert meta["clock_offset_known_ns"] == "0" and "one clock" in meta["clock_offset_reason"]
    # a tracker's pose, never the joint's orientation: stored as the trackers', frame stated
    # (the training style has no position: its poses lie outside the joint's limits)
    assert "/joint/orientation" not in log.streams
    frame = "tracker-relative" if name == "rviz" else "tracker-world"
    assert meta["ground_truth_frame"] == frame and f"ground truth frame: {frame}" in r.err
    jo = log.stream("/tracker/relative")
    gt_rows = _gt_rows(truth)
    np.testing.assert_array_equal(jo.log_time_ns, truth.row_time_ns[gt_rows])
    err = (
        Rotation.from_quat(jo["quat"]).inv() * Rotation.from_quat(truth.quat[gt_rows])
    ).magnitude()
    assert np.degrees(err.max()) < 1e-3  # printed to 6 significant digits at worst

    # all three sensors, the dead one too (said, never dropped)
    assert list(mag["sensor_id"]) == [0, 1, 2] and np.all(mag["field_mT"][:, 2] == 0)
    assert "sensor(s) [2] read 0 on every axis" in r.err
    if name.endswith("glued"):
        assert "header line ran into the first data row" in r.err


def test_legacy_text_log_through_align_train_evaluate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The whole pipeline on a legacy-style text log, figures against the simulator's truth.

    The preset's dead sensor is left out here: a sensor that never reads anything gives the
    models nothing to learn from (the import of the preset as shipped is checked above). Which
    clock offset align applies is calibrate's business; every check below holds for any offset.
    """
    d = load_rig(LEGACY).to_dict()
    d["sim"]["magnetic"]["faults"]["dead_sensors"] = []
    run = simulate(rig_from_dict(d), 22, 100.0)
    truth = write_session(run, tmp_path / "data.log", "rviz", False)
    log, ds, model = tmp_path / "data.mcap", tmp_path / "ds", tmp_path / "mlp"
    assert cli(capsys, "import", truth.path, "-o", log).code == 0
    r = cli(capsys, "align", log, "-o", ds)
    assert r.code == 0, r.err

    # the text's ground truth is the simulator's: each tracker row holds the pose of its poll
    trk = run.trackers
    gt_rows = truth.tracker_row
    poll = np.searchsorted(trk.log_time_ns, truth.row_time_ns[gt_rows], side="right") - 1
    rel_true = Rotation.from_quat(trk.truth.relative_quat[poll])
    noise = np.degrees((rel_true.inv() * Rotation.from_quat(truth.quat[gt_rows])).magnitude())
    sigma = load_rig(LEGACY).sim.trackers.orientation_noise_deg  # per tracker, per axis
    assert np.sqrt(np.mean(noise**2)) < 4 * sigma

    from joint_calib.calibrate.dataset import load_dataset

    frames = load_dataset(ds).frames.sort_values("time_ns")
    # one row per reading at a distinct time, all shifted by the same offset
    times = np.unique(truth.magnetic_time_ns)
    assert len(frames) == len(times)
    shift = times - frames["time_ns"].to_numpy()
    assert np.all(shift == shift[0])
    # the dataset's ground truth is the text's, interpolated at each row's time
    gt_t = truth.row_time_ns[_gt_rows(truth)]
    slerp = Slerp(gt_t, Rotation.from_quat(truth.quat[_gt_rows(truth)]))
    t = frames["time_ns"].to_numpy()
    inside = (t >= gt_t[0]) & (t <= gt_t[-1]) & frames["gt_valid"].to_numpy()
    assert inside.mean() > 0.8
    got = Rotation.from_quat(frames[["quat_x", "quat_y", "quat_z", "quat_w"]].to_numpy()[inside])
    err = np.degrees((got.inv() * slerp(t[inside])).magnitude())
    assert np.percentile(err, 99) < 0.5  # interpolation across a tracker loss differs most

    r = cli(capsys, "train", ds, "--model", "mlp", "-o", model, "--epochs", "2", "--quiet")
    assert r.code == 0, r.err
    r = cli(capsys, "evaluate", model, ds, "--no-speed", "--events", "0", "--json")
    assert r.code == 0, r.err
    acc = json.loads(r.out)["models"][0]["accuracy"]
    pred = tmp_path / "pred.parquet"
    assert cli(capsys, "predict", model, ds, "-o", pred).code == 0
    import pandas as pd

    p = pd.read_parquet(pred)
    test = p[(p["split"] == "test") & p["gt_valid"]]
    # evaluate's figure against one computed here from the predictions and the written truth
    tt = test["time_ns"].to_numpy()
    ok = (tt >= gt_t[0]) & (tt <= gt_t[-1])
    pred_rot = Rotation.from_quat(test[[f"pred_quat_{c}" for c in "xyzw"]].to_numpy()[ok])
    rmse = float(np.sqrt(np.mean(np.degrees((pred_rot.inv() * slerp(tt[ok])).magnitude()) ** 2)))
    # evaluate scores every valid test row but each segment's warm-up readings
    assert acc["frames"] <= len(test) <= acc["frames"] + acc["warmup_frames"]
    assert abs(rmse - acc["geodesic_deg"]["rmse"]) < 0.02 * acc["geodesic_deg"]["rmse"] + 0.5


def _gt_rows(truth: TextLogTruth) -> np.ndarray:
    rows = truth.tracker_row.copy()
    rows[0] = True
    return rows


def test_sample_legacy_text_log_imports_like_its_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """recordings/legacy-rviz.log is recordings/legacy.mcap as the robot's plugin wrote it."""
    from joint_calib.collect.log_format import SENSOR_ERROR_VALUE

    out = tmp_path / "legacy.mcap"
    r = cli(capsys, "import", RECORDINGS / "legacy-rviz.log", "-o", out)
    assert r.code == 0, r.err
    got = read_log(out).stream("/magnetic")
    src = read_log(RECORDINGS / "legacy.mcap", topics=["/magnetic"]).stream("/magnetic")
    assert len(got) == len(src)
    np.testing.assert_array_equal(got["field_mT"], src["field_mT"])
    # times as received by the host, relative (a checkout does not keep the file's mtime)
    np.testing.assert_array_equal(
        got.log_time_ns - got.log_time_ns[0], src.log_time_ns - src.log_time_ns[0]
    )
    assert "reads as ns" in r.err and "modulus 10^9" in r.err
    # the TLV493D's 8-bit error value is recognised without a rig that names the part
    err = np.all(np.isclose(src["field_mT"], -128 * 1.56, atol=0.01), axis=-1)
    assert err.any() and np.all(got["status"][err] & SENSOR_ERROR_VALUE)


def test_sample_text_log_is_its_log_written_by_the_script(tmp_path: Path) -> None:
    """``python -m joint_calib.collect.text_log`` rewrites recordings/legacy-rviz.log exactly."""
    from joint_calib.collect.text_log import main

    out = tmp_path / "again.log"
    assert main([str(RECORDINGS / "legacy.mcap"), "-o", str(out), "--seed", "4"]) == 0
    assert out.read_bytes() == (RECORDINGS / "legacy-rviz.log").read_bytes()
