"""align/calibrate on logs that go wrong in the field: another session's calibration, a known clock
offset, day-long gaps, a zero timestamp, messages logged twice, outputs that cannot be written."""

from __future__ import annotations

import json
import os
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from joint_calib.calibrate.align import align_log, align_logs, calibrate_paths
from joint_calib.calibrate.calibration import CalibrationError, read_calibration
from joint_calib.calibrate.dataset import load_dataset
from joint_calib.collect.log_format import (
    TOPIC_MAGNETIC,
    TOPIC_SIM_TRUTH,
    TOPIC_TARGET,
    TOPIC_TRACKER_BASE,
    TOPIC_TRACKER_MOVING,
    TOPIC_TRACKER_STATE,
    JointOrientationBatch,
    LogWriter,
    MagneticBatch,
    TargetBatch,
    TrackerBatch,
    read_log,
)
from joint_calib.rig import load_rig, rig_from_dict
from tests.helpers import cli

TimeMap = Callable[[np.ndarray], np.ndarray]


def rewrite(
    src: Path,
    dst: Path,
    *,
    times: TimeMap | None = None,
    twice: bool = False,
    metadata: dict[str, dict[str, str]] | None = None,
) -> Path:
    """A copy of a simulated log through the log writer: every stream's times mapped by ``times``,
    every message written twice with ``twice`` (as a duplicated chunk leaves them), extra
    metadata records added."""
    log = read_log(src)
    f = times or (lambda t: t)
    mag, tg = log.stream(TOPIC_MAGNETIC), log.stream(TOPIC_TARGET)
    base, mov, st = (
        log.stream(t) for t in (TOPIC_TRACKER_BASE, TOPIC_TRACKER_MOVING, TOPIC_TRACKER_STATE)
    )
    with LogWriter(dst, sensor_ids=list(mag["sensor_id"])) as w:
        for name, record in log.metadata.items():
            if name != "format":
                w.add_metadata(name, record)
        for name, record in (metadata or {}).items():
            w.add_metadata(name, record)
        for _ in range(2 if twice else 1):
            w.write_magnetic(
                MagneticBatch(
                    f(mag.log_time_ns),
                    f(mag.publish_time_ns),
                    mag["field_mT"],
                    mag["status"],
                    mag["temperature_c"],
                    mag["frame_counter"],
                )
            )
            w.write_targets(TargetBatch(f(tg.log_time_ns), f(tg.publish_time_ns), tg["q"]))
            w.write_trackers(
                TrackerBatch(
                    f(base.log_time_ns),
                    f(base.publish_time_ns),
                    np.stack([base["position_m"], mov["position_m"]], axis=1),
                    np.stack([base["quat"], mov["quat"]], axis=1),
                    st["pose_valid"],
                    st["connected"],
                    st["tracking_result"],
                )
            )
    return dst


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> dict[str, Path]:
    """20 s sessions: two seeds of the default rig (random mountings), and two seeds of a rig whose
    trackers are mounted the same way every session."""
    from joint_calib.collect.recorder import record

    d = tmp_path_factory.mktemp("sessions")
    fixed = load_rig().to_dict()
    fixed["sim"]["trackers"]["mount_random"] = False
    out = {}
    for name, rig, seed in (
        ("a", load_rig(), 21),
        ("b", load_rig(), 22),
        ("fixed1", rig_from_dict(fixed), 23),
        ("fixed2", rig_from_dict(fixed), 24),
    ):
        out[name] = d / f"{name}.mcap"
        record(rig, out[name], duration_s=20, seed=seed, speed="max")
    return out


def test_another_sessions_calibration_is_refused(sessions, tmp_path: Path, capsys) -> None:
    cal_path = tmp_path / "a.json"
    r = cli(capsys, "calibrate", sessions["a"], "-o", cal_path)
    assert r.code == 0, r.err
    # b was recorded with other mountings: its ground truth would be tens of degrees off
    r = cli(capsys, "align", sessions["b"], "--calibration", cal_path, "-o", tmp_path / "b")
    assert r.code == 2 and "the given calibration does not fit this log" in r.error_line
    assert "--trust-calibration" in r.error_line and not (tmp_path / "b").exists()
    r = cli(
        capsys,
        "align",
        sessions["b"],
        "--calibration",
        cal_path,
        "--trust-calibration",
        "-o",
        tmp_path / "b",
    )
    assert r.code == 0 and "fits this log poorly" in r.err
    check = load_dataset(tmp_path / "b").info.calibration.logs[0].mounting_check
    assert check.verdict == "refuse" and check.target_residual.this_log > 10
    # the calibration's own log is not checked against itself, and is accepted
    r = cli(capsys, "align", sessions["a"], "--calibration", cal_path, "-o", tmp_path / "a")
    assert r.code == 0 and "fits this log poorly" not in r.err


def test_a_calibration_of_the_same_mounting_is_accepted(sessions, tmp_path: Path) -> None:
    cal = calibrate_paths([sessions["fixed1"]], settle_s=3.0, knot=1.0, workers=1, command=None)
    own = cal.logs[0].checks
    assert own.field_model and own.raw_residual_median_deg < 5
    a = align_log(sessions["fixed2"], calibration=cal)
    check = a.entry.mounting_check
    assert check.verdict == "ok", check
    assert check.target_residual.this_log < 2 * check.target_residual.calibration_log
    # a version-1 calibration (no field model recorded) still gets the other two checks
    old = {**cal.to_json_dict(), "format_version": "1"}
    for e in old["logs"]:
        e.pop("checks")
    with pytest.raises(CalibrationError, match="does not fit this log"):
        align_log(sessions["b"], calibration=read_calibration(_dump(old, tmp_path / "v1.json")))


def test_field_model_tells_a_wrong_mounting_from_the_right_one(sim_log: Path) -> None:
    """The field-consistency check alone: fitted on the first half of a log, it predicts the second
    half about as well as the first through the right mounting, and far worse through a mounting
    turned by 10°."""
    from scipy.spatial.transform import Rotation

    from joint_calib.calibrate.calibration import GT_MAX_GAP_PERIODS, calibrate_log
    from joint_calib.calibrate.check import FieldModel, orientation_at
    from joint_calib.calibrate.logs import load_log_data

    data = load_log_data(sim_log)
    entry = calibrate_log(data, "xyz")
    tr = data.truth
    rot, ok = orientation_at(tr.t_ns, tr.quat, tr.valid, data.mag_t_ns, entry, GT_MAX_GAP_PERIODS)
    half = np.arange(len(ok)) < len(ok) // 2
    fit, rest = ok & half, ok & ~half
    model = FieldModel.from_dict(
        FieldModel.fit(rot[fit], data.field_mT[fit], data.readings.ok[fit]).to_dict()
    )
    right = model.misfit(rot[rest], data.field_mT[rest], data.readings.ok[rest])
    m = entry.mounting
    turned = entry.model_copy(
        update={
            "mounting": m.model_copy(
                update={
                    "mount_moving_quat": (
                        Rotation.from_rotvec([0, 0, np.radians(10)])
                        * Rotation.from_quat(m.mount_moving_quat)
                    )
                    .as_quat()
                    .tolist()
                }
            )
        }
    )
    rot2, _ = orientation_at(tr.t_ns, tr.quat, tr.valid, data.mag_t_ns, turned, GT_MAX_GAP_PERIODS)
    wrong = model.misfit(rot2[rest], data.field_mT[rest], data.readings.ok[rest])
    print(
        f"\nfield misfit: own {model.misfit_mT:.2f} mT, right {right:.2f}, turned 10° {wrong:.2f}"
    )
    assert right < 2 * model.misfit_mT + 0.5
    assert wrong > 3 * model.misfit_mT + 1


def _dump(cal: dict, path: Path) -> Path:
    from joint_calib.files import dumps_json

    path.write_text(dumps_json(cal))
    return path


def test_the_clock_beside_the_mounting_gives_the_same_calibration(sessions) -> None:
    """With a core to spare calibrate runs the clock offset in a thread beside the mounting fit;
    the entry is the same, field for field, as when they run one after the other."""
    from joint_calib.calibrate.align import euler_and_joint
    from joint_calib.calibrate.calibration import calibrate_log
    from joint_calib.calibrate.logs import load_log_data

    data = load_log_data(sessions["a"])
    euler = euler_and_joint(data)[0]
    one, two = (calibrate_log(data, euler, threads=n) for n in (1, 2))
    for entry in (one, two):
        assert set(entry.timings_s) == {"clock", "mounting", "checks"}
    one_, two_ = (e.model_dump(mode="json", exclude={"timings_s"}) for e in (one, two))
    assert json.dumps(one_, sort_keys=True, default=str) == json.dumps(
        two_, sort_keys=True, default=str
    )
    assert one.clock.uncertainty_ns > 0 and one.mounting.mount_base_std_deg is not None


def test_known_zero_offset_is_kept_and_said(sessions, tmp_path: Path, capsys) -> None:
    """Ground truth from the same rows as the readings (an import of a text log): the offset is
    known to be zero, so calibrate keeps it instead of estimating one."""
    src = read_log(sessions["a"], topics=[TOPIC_MAGNETIC, TOPIC_SIM_TRUTH])
    mag, truth = src.stream(TOPIC_MAGNETIC), src.stream(TOPIC_SIM_TRUTH)
    i = np.searchsorted(truth.publish_time_ns, mag.publish_time_ns)
    out = tmp_path / "imported.mcap"
    reason = "ground truth and magnetic values come from the same rows of the text log"
    with LogWriter(out) as w:
        w.add_metadata("rig", src.metadata["rig"])
        w.add_metadata("import", {"clock_offset_known_ns": "0", "clock_offset_reason": reason})
        w.write_magnetic(
            MagneticBatch(
                mag.log_time_ns, mag.publish_time_ns, mag["field_mT"], mag["status"], None, None
            )
        )
        w.write_joint_orientation(  # stamped like the readings of its row
            JointOrientationBatch(
                mag.publish_time_ns,
                mag.publish_time_ns,
                truth["q"][i],
                truth["quat"][i],
                np.ones(len(mag), bool),
            )
        )
    r = cli(capsys, "calibrate", out, "-o", tmp_path / "c.json")
    assert r.code == 0, r.err
    clock = json.loads((tmp_path / "c.json").read_text())["logs"][0]["clock"]
    assert clock["offset_ns"] == 0 and clock["known"] and clock["note"] == reason
    assert "known from the log" in clock["method"] and "coarse_peak" not in clock
    assert "clock offset known from the log: 0 ms" in r.err and "not estimated" in r.err
    r = cli(capsys, "align", out, "-o", tmp_path / "ds")
    assert r.code == 0, r.err
    r = cli(capsys, "info", tmp_path / "ds")
    assert "clock offset 0.000 ms (known, not estimated)" in r.out


def test_day_long_gap_and_a_zero_stamp_cost_what_the_data_cost(sessions, tmp_path: Path) -> None:
    """Memory follows the data: a 10^6 s gap in the middle, or one reading stamped 0 (a zero in an
    epoch-seconds column), used to ask for 11 GB and 2.5 TiB."""
    src = read_log(sessions["a"], topics=[TOPIC_MAGNETIC])
    mid = int(np.median(src.stream(TOPIC_MAGNETIC).publish_time_ns))
    gap = rewrite(
        sessions["a"],
        tmp_path / "gap.mcap",
        times=lambda t: np.where(t > mid, t + 10**15, t).astype(np.int64),
    )
    first = int(src.stream(TOPIC_MAGNETIC).publish_time_ns[0])
    zero = rewrite(
        sessions["a"],
        tmp_path / "zero.mcap",
        times=lambda t: np.where(t == first, 0, t).astype(np.int64),
    )
    plain = align_log(sessions["a"])
    for path in (gap, zero):
        tracemalloc.start()
        a = align_log(path)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 600e6, f"{path.name}: peak {peak / 1e6:.0f} MB"
        assert len(a.frames) == len(src.stream(TOPIC_MAGNETIC))
        assert a.frames["gt_valid"].mean() > 0.9
        # the same clock offset as without the gap (within a fraction of a millisecond)
        err, base = (x.entry.truth_check.clock_offset_error_ms for x in (a, plain))
        assert abs(err - base) < 0.3, (path.name, err, base)


def test_messages_logged_twice_give_the_same_rows(sessions, tmp_path: Path) -> None:
    twice = rewrite(sessions["a"], tmp_path / "twice.mcap", twice=True)
    a, b = align_log(sessions["a"]), align_log(twice)
    assert len(b.frames) == len(a.frames)
    for col in ("time_ns", "mag_s0_x", "mag_s3_ok", "q0", "gt_valid"):
        np.testing.assert_allclose(
            b.frames[col].to_numpy(float), a.frames[col].to_numpy(float), atol=1e-3, err_msg=col
        )
    assert any("delivered twice" in w for w in b.warnings)
    assert b.entry.truth_check.mount_base_error_deg < 0.3


def test_outputs_are_whole_or_absent(sessions, tmp_path: Path, capsys, monkeypatch) -> None:
    out = tmp_path / "ds"
    ds, _ = align_logs([sessions["a"]], out, workers=1)
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    # a write that dies half-way leaves the old dataset as it was, and no temporary folder
    import pyarrow.parquet as pq

    def boom(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(pq, "write_table", boom)
    r = cli(capsys, "align", sessions["b"], "-o", out, "--force")
    assert r.code == 2 and "no space left on the device" in r.error_line
    monkeypatch.undo()
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
    assert load_dataset(out).fingerprint == ds.fingerprint
    # a read-only folder and a path below a file: one line each, before any log is read
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        r = cli(capsys, "align", sessions["a"], "-o", ro / "ds")
        assert r.code == 2 and "not writable" in r.error_line
        r = cli(capsys, "calibrate", sessions["a"], "-o", ro / "c.json")
        assert r.code == 2 and "not writable" in r.error_line
    (tmp_path / "file").write_text("x")
    for command in ("align", "calibrate"):
        r = cli(capsys, command, sessions["a"], "-o", tmp_path / "file" / "x")
        assert r.code == 2 and "is a file, not a folder" in r.error_line


def test_cheap_checks_come_before_reading_any_log(tmp_path: Path, capsys, monkeypatch) -> None:
    """--split by-log's log count, the options and the output path are refused before any log is
    read (a log that does not exist is never opened)."""
    import joint_calib.calibrate.logs as logs

    def never(*args, **kwargs):
        raise AssertionError("a log was read before the cheap checks")

    monkeypatch.setattr(logs, "read_log", never)
    missing = tmp_path / "nowhere.mcap"
    for args, needle in (
        (("--split", "by-log"), "--split by-log needs at least 3 logs for the non-zero fractions"),
        (("--block-s", "0"), "--block-s 0.0: expected > 0 seconds"),
        (("--fractions", "0.5,0.5,nan"), "--fractions '0.5,0.5,nan': expected three"),
    ):
        r = cli(capsys, "align", missing, *args, "-o", tmp_path / "ds")
        assert r.code == 2 and needle in r.error_line, r.err
    (tmp_path / "file").write_text("")
    r = cli(capsys, "align", missing, "-o", tmp_path / "file" / "ds")
    assert r.code == 2 and "is a file, not a folder" in r.error_line
